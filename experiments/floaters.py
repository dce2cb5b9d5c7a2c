"""Floaters on a forward-facing run: opaque pixels of the held-out views that render
nearer than anything COLMAP saw from that camera, and the share of the view's squared
error they hold (what removing them could win back at most).

LLFF's poses_bounds.npy gives each photo the depth range of the sparse points it sees
(COLMAP's 0.1 percentile as its near bound). A pixel whose rendered depth (the expected
NDC depth t' = 1 - 1/Z over its opacity, for opacity > 0.5) lies in front of a margin
(--margins) times its view's near bound sits in front of every reconstructed point: a floater. A
pixel blending a near and a far surface renders between them, so it is not counted.
The world depth Z is along the average camera's axis (NDC's), which fern's
forward-facing cameras share to within their small offsets.

    python -m experiments.floaters --run=runs/benchmark/fern-budget-15m/cheaper_hash \
        --out=experiments/results/fern-floaters
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

import numpy as np  # noqa: E402
from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402
from experiments.bench.configs import config_of_run  # noqa: E402

flags.DEFINE_string("run", "", "A trained LLFF run folder (its config.json and checkpoints).")
flags.DEFINE_string("out", "", "Folder for floaters.json and floaters.md.")
flags.DEFINE_list("margins", ["0.8", "1.0"], "A floater renders nearer than this times its "
                  "view's near bound (one table column each).")
FLAGS = flags.FLAGS


def near_bounds(data_dir: str, bd_factor: float = 0.75) -> np.ndarray:
    """[N] each photo's near bound in the loader's units (data/llff.py scales the scene
    so the nearest bound of all is 1 / bd_factor)."""
    bounds = np.load(os.path.join(data_dir, "poses_bounds.npy"))[:, 15:].astype(np.float64)
    return bounds[:, 0] / (bounds.min() * bd_factor)


def floater_mask(depth: np.ndarray, acc: np.ndarray, near_z: float) -> np.ndarray:
    """[H, W] bool: opaque pixels whose NDC depth t' (depth / acc) lies in front of world
    depth near_z (t' = 1 - 1 / Z, NDC's near plane at Z = 1)."""
    t = depth / np.maximum(acc, 1e-6)
    return (acc > 0.5) & (t < 1.0 - 1.0 / max(near_z, 1.0 + 1e-6))


def main(argv) -> None:
    from cheaper_nerf_tf.evaluation.metrics import psnr
    from cheaper_nerf_tf.training.run import load_run

    run = load_run(config_of_run(FLAGS.run), log=print)
    s = run.scene
    if not s.ndc:
        raise SystemExit(f"error: {s.name} is not rendered in NDC: this measure is for "
                         "LLFF forward-facing scenes")
    near = near_bounds(run.cfg.data.data_dir)
    margins = [float(m) for m in FLAGS.margins]
    views = []
    for pos in run.score_positions("test"):
        i = s.splits["test"][pos]
        target = np.asarray(s.images[i], np.float32)
        out = run.render_image(s.poses[i])
        pred = np.clip(out["rgb"], 0.0, 1.0)
        err = np.sum((pred - target) ** 2, -1)
        view = {"view": int(i), "psnr": psnr(pred, target), "by_margin": []}
        for m in margins:
            # the camera's own offset along NDC's axis: a point near[i] in front of it sits
            # at world depth near[i] - c_z
            mask = floater_mask(out["depth"], out["acc"], m * near[i] - float(s.poses[i][2, 3]))
            share = float(err[mask].sum() / max(err.sum(), 1e-12))
            view["by_margin"].append({"margin": m, "pixels": float(mask.mean()),
                                      "error_share": share})
        views.append(view)
        print(view)
    report = {"command": commands.command("experiments.floaters", sys.argv[1:]),
              "run": FLAGS.run, "step": run.step_value, "views": views,
              "psnr": float(np.mean([v["psnr"] for v in views]))}
    head = " | ".join(f"pixels, error share at {m}" for m in margins)
    lines = [f"# Floaters ({s.name}, step {run.step_value}): opaque pixels in front of a "
             "margin times their view's nearest COLMAP depth", "", "Command:", "",
             f"    {report['command']}", "", f"| test view | PSNR | {head} |",
             "|---|---|" + "---|" * len(margins)]
    for v in views:
        cells = " | ".join(f"{100 * b['pixels']:.3f}%, {100 * b['error_share']:.2f}%"
                           for b in v["by_margin"])
        lines.append(f"| {v['view']} | {v['psnr']:.2f} | {cells} |")
    lines += ["", "Error share: the floater pixels' part of the view's squared error (PSNR "
              "would gain at most -10 log10(1 - share) without it)."]
    commands.write_result(FLAGS.out, "floaters", report, lines)


if __name__ == "__main__":
    app.run(main)
