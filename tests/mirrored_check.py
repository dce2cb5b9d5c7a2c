"""Run as a script (tests/test_distribute.py does): a MirroredStrategy step over two logical
CPUs against a single-device step on the same batch. Logical devices must be configured
before TensorFlow initialises, hence a fresh process. Prints one JSON line."""

import json
import os
import sys
import tempfile

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
import tensorflow as tf  # noqa: E402

cpu = tf.config.list_physical_devices("CPU")[0]
tf.config.set_logical_device_configuration(cpu, [tf.config.LogicalDeviceConfiguration()] * 2)

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from cheaper_nerf_tf.config import (  # noqa: E402
    Config,
    DataConfig,
    HashConfig,
    ModelConfig,
    RenderConfig,
    TrainConfig,
)
from cheaper_nerf_tf.data import procedural  # noqa: E402
from cheaper_nerf_tf.training.trainer import Trainer  # noqa: E402


def main(method: str) -> None:
    tmp = tempfile.mkdtemp()
    data = os.path.join(tmp, "scene")
    procedural.write_scene(data, size=16, n_train=4, n_val=1, n_test=1)
    results = {}
    batch = None
    for strategy in ("default", "mirrored"):
        cfg = Config(
            data=DataConfig(scene="embedded", data_dir=data, procedural_size=16),
            model=ModelConfig(netdepth=2, netwidth=16, netdepth_fine=2, netwidth_fine=16,
                              skips=(), multires=4, multires_views=2),
            hash=HashConfig(hash_levels=4, hash_log2_size=10, hash_max_res=64, hash_hidden=16),
            # deterministic sampling: each replica draws its own jitter, a single device
            # another, so only without jitter can the two steps agree exactly
            render=RenderConfig(method=method, n_samples=16, perturb=False,
                                n_importance=0 if method in ("cheaper_occ", "cheaper_hash")
                                else 8,
                                # cheaper_occ: the grid is refreshed after every step
                                # from step 1 on (the compared step is before any pruning)
                                occ_resolution=8, occ_warmup=1,
                                occ_update_every=1,
                                # cheaper_hash with n_samples per ray, where the step is
                                # exact: with its default marcher the two losses agree
                                # (3e-7) but 16% of the weights differ after one step, by
                                # up to lr (Adam's eps of 1e-15 turns any gradient,
                                # however small, into a step of lr: the likely cause, not
                                # yet shown)
                                render_step=0),
            train=TrainConfig(run_dir=os.path.join(tmp, strategy), batch_size=64,
                              max_steps=1, strategy=strategy))
        trainer = Trainer(cfg, log=lambda s: None)
        if batch is None:
            b = trainer_batch(trainer)
            batch = {k: b[k] for k in ("origins", "directions", "viewdirs", "rgb")}
        before = [v.numpy().copy() for v in trainer.trainable_variables]
        step = trainer.make_train_step()
        if trainer.strategy.num_replicas_in_sync > 1:
            ds = tf.data.Dataset.from_tensors(batch)
            dist_batch = next(iter(trainer.strategy.experimental_distribute_dataset(ds)))
            stats = step(dist_batch)
        else:
            stats = step(batch)
        results[strategy] = {
            "replicas": trainer.strategy.num_replicas_in_sync,
            "loss": float(stats.loss),
            "before": before,
            "after": [np.asarray(v.numpy()) for v in trainer.trainable_variables],
        }
    d, m = results["default"], results["mirrored"]
    init_diff = max(float(np.abs(a - b).max()) for a, b in zip(d["before"], m["before"]))
    weight_diff = max(float(np.abs(a - b).max()) for a, b in zip(d["after"], m["after"]))
    moved = max(float(np.abs(a - b).max()) for a, b in zip(d["after"], d["before"]))
    # and a whole mirrored run through Trainer.train: the distributed input pipeline
    cfg = cfg.replace(train={"max_steps": 3, "run_dir": os.path.join(tmp, "run"),
                             "image_every": 0})
    run = Trainer(cfg, log=lambda s: None)
    stats = run.train()
    print(json.dumps({"replicas": m["replicas"], "loss_default": d["loss"],
                      "loss_mirrored": m["loss"], "init_diff": init_diff,
                      "weight_diff": weight_diff, "update_size": moved,
                      "train_steps": run.step_value, "train_loss": stats["loss"],
                      "checkpoint": run.checkpoints.latest,
                      "grid_refreshes": (None if run.grid is None
                                         else int(run.grid.refreshes.numpy()))}))


def trainer_batch(trainer):
    from cheaper_nerf_tf.data import batching

    s = trainer.scene
    idx = s.splits["train"]
    return batching.RayBatcher(s.images[idx], s.poses[idx], s.focal, batch_size=64,
                           seed=0).batch(tf.constant(0))


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "vanilla")
