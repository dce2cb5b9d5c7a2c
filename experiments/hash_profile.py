"""Where a cheaper_hash training step's time goes: the field against everything else.

    python -m experiments.hash_profile [--data_dir=...lego_100] [--batch_sizes=1024,4096]

For each batch size: a cheaper_hash run on lego_100 trained past its grid's warm-up
(--warm steps), then --steps timed steps (median). The field's part is measured apart
on the same number of points (the step's mean MLP points, at points drawn where the
grid is occupied): its forward and backward under XLA (the step's own path) and an Adam
update of its variables, median of as many calls. Prints and writes hash_profile.json /
.md into --out: seconds per step, MLP points per step, points per second through the
step, and the field's share.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time

import numpy as np
from absl import app, flags

from experiments.bench import commands

flags.DEFINE_string("data_dir", os.path.join(os.path.dirname(__file__), "..", "..", "shared",
                                             "data", "nerf_synthetic", "lego_100"),
                    "A Blender-layout scene.")
flags.DEFINE_list("batch_sizes", ["1024", "4096"], "Rays per step to profile.")
flags.DEFINE_integer("warm", 400, "Steps trained before timing (past the grid's warm-up).")
flags.DEFINE_integer("steps", 100, "Steps (and field calls) timed.")
flags.DEFINE_string("out", "", "Output folder (default: print only).")
FLAGS = flags.FLAGS


def profile(batch_size: int, root: str):
    import tensorflow as tf

    from cheaper_nerf_tf.cli.flags import config_from_flagfile
    from cheaper_nerf_tf.training.trainer import Trainer

    cfg = config_from_flagfile("experiments/configs/lego.flags", [
        "--method=cheaper_hash", f"--data_dir={FLAGS.data_dir}", f"--batch_size={batch_size}",
        f"--run_dir={os.path.join(root, str(batch_size))}", "--image_every=0",
        "--ckpt_every=0", "--precision=float32", "--log_every=50",
        f"--max_steps={FLAGS.warm + FLAGS.steps}"])
    trainer = Trainer(cfg, log=lambda s: None)
    trainer.train(until=FLAGS.warm)
    n0 = len(trainer.step_times)
    stats = trainer.train()
    step = float(np.median(trainer.step_times[n0:]))
    points = int(round(stats["mean_mlp_points"]))
    field = trainer.coarse
    # points where the grid is occupied, with view directions: what the step feeds it
    grid = trainer.grid
    cells = tf.random.shuffle(tf.where(grid.occupied)[:, 0], seed=0)
    cells = tf.gather(cells, tf.range(points) % tf.shape(cells)[0])
    pts = grid.cell_points(cells, tf.random.stateless_uniform([points, 3], [0, 1]))
    dirs = tf.math.l2_normalize(tf.random.stateless_normal([points, 3], [0, 2]), -1)
    opt = trainer.optimizer
    variables = field.trainable_variables

    @tf.function
    def field_step(p, d):
        with tf.GradientTape() as tape:
            rgb, sigma = field.query(p, d)
            loss = tf.reduce_mean(rgb) + tf.reduce_mean(sigma) * 1e-3
        grads = tape.gradient(loss, variables)
        opt.apply_gradients(zip(grads, variables))
        return loss

    field_step(pts, dirs).numpy()  # trace and compile
    times = []
    for _ in range(FLAGS.steps):
        t0 = time.perf_counter()
        field_step(pts, dirs).numpy()
        times.append(time.perf_counter() - t0)
    f = float(np.median(times))
    return {"batch_size": batch_size, "seconds_per_step": step, "mlp_points_per_step": points,
            "points_per_second_in_step": points / step, "field_seconds": f,
            "field_points_per_second": points / f, "field_share": f / step,
            "occupied_fraction": float(grid.occupied_fraction().numpy())}


def main(argv):
    rows = []
    with tempfile.TemporaryDirectory(prefix="hash-profile-") as root:
        for b in FLAGS.batch_sizes:
            rows.append(profile(int(b), root))
            print(json.dumps(rows[-1]), flush=True)
    cmd = commands.command("experiments.hash_profile", sys.argv[1:])
    lines = ["# Where a cheaper_hash step's time goes", "", "Command:", "", f"    {cmd}", "",
             "| rays/step | s/step | MLP points/step | points/s through the step | field "
             "fwd+bwd+Adam s | field points/s | field's share |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['batch_size']} | {r['seconds_per_step']:.4f} | "
                     f"{r['mlp_points_per_step']} | {r['points_per_second_in_step']:.0f} | "
                     f"{r['field_seconds']:.4f} | {r['field_points_per_second']:.0f} | "
                     f"{100 * r['field_share']:.0f}% |")
    print("\n".join(lines))
    if FLAGS.out:
        os.makedirs(FLAGS.out, exist_ok=True)
        commands.write_json(os.path.join(FLAGS.out, "hash_profile.json"),
                            {"command": cmd, "rows": rows})
        with open(os.path.join(FLAGS.out, "hash_profile.md"), "w") as fh:
            fh.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    app.run(main)
