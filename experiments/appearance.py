"""How much of a trained run's error is its photos' exposure: every scored test view as
it renders and after the best per-view, per-channel gain and offset (least squares
against the photo), an upper bound on what a per-image appearance code (NeRF-W, Zip-NeRF's
exposure) could win back; and the training photos' mean brightness, relative to their
median, as a first look at how much the capture's exposure moves.

    python -m experiments.appearance --run=runs/benchmark/fern-budget-15m/cheaper_hash \
        --out=experiments/results/fern-appearance
    python -m experiments.appearance --run=runs/fruit-15m --from_eval \
        --out=experiments/results/fruit-15m/appearance

--from_eval reads the views make eval rendered (<run>/eval_test, 8-bit PNGs, with its
metrics.json) instead of rendering them again: 11 photos at 806x605 take 10 minutes of a
2-core CPU to render.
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
flags.DEFINE_bool("from_eval", False, "Read the views make eval wrote into <run>/eval_test "
                  "instead of rendering them.")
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


def rendered_views(run):
    """(scene index, rgb [H, W, 3] in [0, 1]) of each scored test view: rendered now, or
    read from make eval's PNGs with --from_eval (their order is metrics.json's)."""
    s = run.scene
    if not FLAGS.from_eval:
        for pos in run.score_positions("test"):
            i = s.splits["test"][pos]
            yield i, run.render_image(s.poses[i])["rgb"]
        return
    import json

    import imageio.v2 as imageio

    folder = os.path.join(FLAGS.run, "eval_test")
    path = os.path.join(folder, "metrics.json")
    if not os.path.isfile(path):
        raise SystemExit(f"--from_eval: {path} not found: run make eval on the run first")
    with open(path) as f:
        scored = json.load(f)
    if scored["step"] != run.step_value:
        raise SystemExit(f"--from_eval: {path} scored step {scored['step']}, the run's "
                         f"checkpoint is step {run.step_value}: run make eval again")
    for n, view in enumerate(scored["per_image"]):
        png = imageio.imread(os.path.join(folder, f"{n:03d}_rgb.png"))
        yield int(view["index"]), png[..., :3].astype(np.float32) / 255.0


def main(argv) -> None:
    from cheaper_nerf_tf.evaluation.metrics import psnr
    from cheaper_nerf_tf.training.run import load_run

    run = load_run(config_of_run(FLAGS.run), log=print)
    s = run.scene
    views = []
    for i, pred in rendered_views(run):
        target = np.asarray(s.images[i], np.float32)  # [H, W, 3] in [0, 1]
        views.append({"view": int(i), "psnr": psnr(pred, target),
                      "psnr_affine": psnr(best_affine(pred, target), target)})
        print(views[-1])
    train = [float(np.asarray(s.images[i], np.float32).mean()) for i in s.splits["train"]]
    rel = np.asarray(train) / np.median(train)
    report = {"command": commands.command("experiments.appearance", sys.argv[1:]),
              "run": FLAGS.run, "step": run.step_value, "from_eval": FLAGS.from_eval, "views": views,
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
