"""How much of a trained run's error is its photos' exposure: every scored test view as
it renders and after the best per-view, per-channel gain and offset (least squares
against the photo), an upper bound on what a per-image appearance code (NeRF-W, Zip-NeRF's
exposure) could win back; and the training photos' mean brightness, relative to their
median, as a first look at how much the capture's exposure moves.

    python -m experiments.appearance --run=runs/benchmark/fern-budget-15m/cheaper_hash \
        --out=experiments/results/fern-appearance
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402
from experiments.bench.configs import config_of_run  # noqa: E402

flags.DEFINE_string("run", "", "A trained run folder (its config.json and checkpoints).")
flags.DEFINE_string("out", "", "Folder for appearance.json and appearance.md.")
FLAGS = flags.FLAGS


def best_affine(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """pred [H, W, 3] after the per-channel gain and offset that best fit target."""
    out = np.empty_like(pred)
    for c in range(3):
        x, y = pred[..., c].ravel(), target[..., c].ravel()
        gain, offset = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)[0]
        out[..., c] = gain * pred[..., c] + offset
    return np.clip(out, 0.0, 1.0)


def main(argv) -> None:
    from cheaper_nerf_tf.evaluation.metrics import psnr
    from cheaper_nerf_tf.training.run import load_run

    run = load_run(config_of_run(FLAGS.run), log=print)
    s = run.scene
    views = []
    for pos in run.score_positions("test"):
        i = s.splits["test"][pos]
        target = np.asarray(s.images[i], np.float32)  # [H, W, 3] in [0, 1]
        pred = run.render_image(s.poses[i])["rgb"]
        views.append({"view": int(i), "psnr": psnr(pred, target),
                      "psnr_affine": psnr(best_affine(pred, target), target)})
        print(views[-1])
    train = [float(np.asarray(s.images[i], np.float32).mean()) for i in s.splits["train"]]
    rel = np.asarray(train) / np.median(train)
    report = {"command": commands.command("experiments.appearance", sys.argv[1:]),
              "run": FLAGS.run, "step": run.step_value, "views": views,
              "psnr": float(np.mean([v["psnr"] for v in views])),
              "psnr_affine": float(np.mean([v["psnr_affine"] for v in views])),
              "train_brightness_relative": rel.round(4).tolist()}
    lines = [f"# Exposure: what a per-view colour fit wins back ({s.name}, step "
             f"{run.step_value})", "", "Command:", "", f"    {report['command']}", "",
             "| test view | PSNR | after the best per-channel gain and offset |",
             "|---|---|---|"]
    lines += [f"| {v['view']} | {v['psnr']:.2f} | {v['psnr_affine']:.2f} |" for v in views]
    lines += [f"| mean | {report['psnr']:.2f} | {report['psnr_affine']:.2f} |", "",
              f"Training photos' mean brightness relative to their median: "
              f"{rel.min():.3f} to {rel.max():.3f} (std {rel.std():.3f})."]
    commands.write_result(FLAGS.out, "appearance", report, lines)


if __name__ == "__main__":
    app.run(main)
