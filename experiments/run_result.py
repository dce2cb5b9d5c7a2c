"""A results folder from a run a user made: `make train ... BUDGET=15m`, then `make eval`.

    python -m experiments.run_result --run=runs/fern-15m --out=experiments/results/fern-15m-avx2 \
        --made_by="make train SCENE=fern DATA_DIR=... BUDGET=15m ARGS=--run_dir=runs/fern-15m" \
        --made_by="make eval SCENE=fern DATA_DIR=... ARGS=--run_dir=runs/fern-15m" \
        --anchor="NeRF 26.17-26.29 (images_8, every 8th photo held out)"

The figures come from the run folder as the project wrote them: the machine and the
settings from config.json (recorded when training began), the steps and training seconds
from the checkpoints' elapsed.json, the scores from make eval's metrics.json, which must
be of the run's last checkpoint. --made_by records the commands that made the run (the
run folder cannot know how make was called); --anchor a published figure at the same
pixels and split. Writes result.json, result.md and the first scored view (view-000.png).
"""

from __future__ import annotations

import json
import os
import shutil
import sys

from absl import app, flags

from experiments.bench import commands

flags.DEFINE_string("run", "", "The run folder (config.json, checkpoints/, metrics.json).")
flags.DEFINE_string("out", "", "The results folder to write.")
flags.DEFINE_multi_string("made_by", [], "A command that made the run, as typed.")
flags.DEFINE_string("anchor", "", "A published figure at the same pixels and split.")
FLAGS = flags.FLAGS


def _read(path: str, what: str) -> dict:
    if not os.path.isfile(path):
        raise SystemExit(f"{path} not found: {what}")
    with open(path) as f:
        return json.load(f)


def summary(run: str) -> dict:
    """The run's machine, settings, training and scores (what result.md shows)."""
    cfg = _read(os.path.join(run, "config.json"), "not a run folder (make train writes it)")
    elapsed = _read(os.path.join(run, "checkpoints", "elapsed.json"),
                    "the run has no checkpoint yet")
    scored = _read(os.path.join(run, "metrics.json"), "run make eval on the run first")
    step = max(int(k) for k in elapsed)
    if int(scored["step"]) != step:
        raise SystemExit(f"{run}/metrics.json scored step {scored['step']}, the last "
                         f"checkpoint is step {step}: run make eval again")
    keys = ("psnr", "ssim", "lpips_vgg", "lpips_alex")
    return {"device": cfg["device"], "scene": cfg["scene_summary"],
            "precision": cfg.get("precision_choice", ""), "method": cfg["render"]["method"],
            "n_samples": cfg["render"]["n_samples"], "batch_size": cfg["train"]["batch_size"],
            "steps": step, "train_seconds": float(elapsed[str(step)]),
            "views": int(scored["num_images"]), "size": scored["size"],
            **{k: float(scored[k]) for k in keys if k in scored},
            "per_view": [{"view": int(v["index"]), "psnr": float(v["psnr"]),
                          "ssim": float(v["ssim"])} for v in scored["per_image"]]}


def main(argv) -> None:
    if not FLAGS.run or not FLAGS.out:
        raise SystemExit("give --run=<run folder> and --out=<results folder>")
    s = summary(FLAGS.run)
    cmd = commands.command("experiments.run_result", sys.argv[1:])
    report = {"command": cmd, "made_by": list(FLAGS.made_by), "anchor": FLAGS.anchor, **s}
    h, w = s["size"]
    lines = [f"# {s['method']} on {s['scene'].split(':')[0]}: {s['steps']} steps in "
             f"{s['train_seconds']:.0f} s of training", "", "Made by:", ""]
    lines += [f"    {c}" for c in FLAGS.made_by] or ["    (not given)"]
    lines += ["", "Written by:", "", f"    {cmd}", "",
              f"Machine: {s['device']}. Scene: {s['scene']}. Precision: {s['precision']}. "
              f"{s['n_samples']} samples a ray, {s['batch_size']} rays a step.", "",
              "| held-out views | pixels | PSNR | SSIM | LPIPS (VGG) | LPIPS (Alex) | published, "
              "same pixels |", "|---|---|---|---|---|---|---|",
              f"| {s['views']} | {w}x{h} | {s['psnr']:.2f} | {s['ssim']:.3f} | "
              f"{s.get('lpips_vgg', float('nan')):.3f} | {s.get('lpips_alex', float('nan')):.3f} "
              f"| {FLAGS.anchor or '-'} |", "", "Per view: " + ", ".join(
                  f"{v['view']}: {v['psnr']:.2f} dB / {v['ssim']:.3f}" for v in s["per_view"]),
              "", "![the first held-out view](view-000.png)"]
    commands.write_result(FLAGS.out, "result", report, lines)
    shutil.copyfile(os.path.join(FLAGS.run, "eval_test", "000_rgb.png"),
                    os.path.join(FLAGS.out, "view-000.png"))


if __name__ == "__main__":
    app.run(main)
