"""A fingerprint of each method's training, to compare two checkouts bit for bit:

    python -m experiments.fingerprint --out=/tmp/a.json            (in one checkout)
    python -m experiments.fingerprint --out=/tmp/b.json --compare=/tmp/a.json  (another)

Each case trains a tiny run on the embedded scene (16x16) for --steps steps, one train()
call a step, and records a digest of every trainable variable, the loss of each step and
a digest of a rendered test view. A refactor that keeps every method's outputs
bit-identical keeps every digest; run both on one machine (another CPU's kernels round
differently), e.g. an older commit from a git worktree with its own ops built.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from typing import Dict

from absl import app, flags

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402

# (method, render settings, train settings): every sampler and the passes that differ
CASES = {
    "vanilla_fine": ("vanilla", {"n_importance": 8}, {}),
    "cheaper_fine": ("cheaper", {"n_importance": 8}, {}),
    "occ_prune_fine": ("cheaper_occ", {"n_importance": 8, "render_step": 0.0,
                                       "occ_warmup": 6, "occ_update_every": 4}, {}),
    "occ_prune_stop": ("cheaper_occ", {"render_step": 0.0, "occ_warmup": 6,
                                       "occ_update_every": 4, "march_segments": 4,
                                       "points_per_ray": 2}, {}),
    "occ_march": ("cheaper_occ", {"render_step": -1.0, "occ_warmup": 6,
                                  "occ_update_every": 4}, {}),
    "hash_march": ("cheaper_hash", {"occ_warmup": 6, "occ_update_every": 4},
                   {"distortion": 0.01}),
    "hash_march_tf": ("cheaper_hash", {"occ_warmup": 6, "occ_update_every": 4,
                                       "kernels": "tf"}, {}),
    "prop": ("cheaper_prop", {}, {"distortion": 0.01}),
    "prop_pool2": ("cheaper_prop", {"pool_factor": 2}, {}),
}

flags.DEFINE_string("out", "", "Write the fingerprints here (JSON).")
flags.DEFINE_string("compare", "", "Fingerprints to compare with (exit 1 where any differs).")
flags.DEFINE_list("cases", list(CASES), "Cases to run.")
flags.DEFINE_integer("steps", 12, "Train steps a case.")
FLAGS = flags.FLAGS


def digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def fingerprint(name: str, data_dir: str, root: str, steps: int) -> Dict:
    """One case's digests (weights, view) and per-step losses."""
    from cheaper_nerf_tf.config import (
        Config,
        DataConfig,
        HashConfig,
        ModelConfig,
        RenderConfig,
        TrainConfig,
    )
    from cheaper_nerf_tf.training.trainer import Trainer

    method, render, train = CASES[name]
    cfg = Config(data=DataConfig(scene="embedded", data_dir=data_dir, procedural_size=16),
                 model=ModelConfig(netdepth=2, netwidth=16, netdepth_fine=2, netwidth_fine=16,
                                   skips=(), multires=4, multires_views=2),
                 hash=HashConfig(hash_levels=4, hash_log2_size=10, hash_max_res=64,
                                 hash_hidden=16),
                 render=RenderConfig(method=method, n_samples=16, chunk=256, **render),
                 train=TrainConfig(run_dir=os.path.join(root, name), batch_size=64,
                                   max_steps=steps, log_every=1, image_every=1000,
                                   ckpt_every=1000, eval_max_images=1, **train))
    trainer = Trainer(cfg, log=lambda s: None)
    losses = [float(trainer.train(until=s).get("loss", float("nan")))
              for s in range(1, steps + 1)]
    view = trainer.render_image(trainer.scene.poses[trainer.scene.splits["test"][0]])
    return {"weights": digest([v.numpy() for v in trainer.trainable_variables]),
            "view": digest([view["rgb"], view["depth"]]), "losses": losses}


def main(argv) -> int:
    from cheaper_nerf_tf.data import procedural

    root = tempfile.mkdtemp()
    data = os.path.join(root, "scene")
    procedural.write_scene(data, size=16, n_train=6, n_val=2, n_test=2)
    out = {}
    for name in FLAGS.cases:
        out[name] = fingerprint(name, data, root, FLAGS.steps)
        print(name, out[name]["weights"], out[name]["view"], flush=True)
    if FLAGS.out:
        with open(FLAGS.out, "w") as f:
            json.dump(out, f, indent=1)
    if FLAGS.compare:
        with open(FLAGS.compare) as f:
            other = json.load(f)
        differ = [n for n in out if n in other and other[n] != out[n]]
        print("differ: " + ", ".join(differ) if differ else
              f"bit-identical: {', '.join(n for n in out if n in other)}")
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    sys.exit(app.run(main))
