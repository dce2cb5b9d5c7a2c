"""Runs of one capture side by side, scored on the same held-out pixels: the four 64x64
patches of every held-out photo that capture_peer.py scores (experiments/peers/patches.py),
which take a minute of one core to render where the whole photos take ten.

    for each setting, on its own core:  taskset -c <core> python -m cheaper_nerf_tf.cli.train \
        --flagfile=experiments/configs/custom.flags \
        --flagfile=experiments/configs/custom/cheaper_prop.flags --method=cheaper_prop \
        --data_dir=<capture> --budget=5m --run_dir=runs/ab/<name> <its flags>
    python -m experiments.capture_ab --runs=runs/ab/<a>,runs/ab/<b> --out=experiments/results/<name>

Writes capture_ab.json and capture_ab.md: each run's steps, training seconds, the flags it
differs from the first by, and PSNR, SSIM and LPIPS (Alex) on the patches.
"""

from __future__ import annotations

import json
import os
import sys

os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")

from absl import app, flags  # noqa: E402

from experiments.bench import commands  # noqa: E402

flags.DEFINE_list("runs", [], "Trained run folders of one capture, the reference first.")
flags.DEFINE_string("out", "", "Folder for capture_ab.json and capture_ab.md.")
FLAGS = flags.FLAGS


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def differences(configs: list) -> list:
    """Each config's settings that differ from the first's (run folders aside)."""
    first = _flat(configs[0])
    skip = ("train.run_dir", "train.fresh", "precision_choice", "scene_summary", "device")
    return [{k: v for k, v in _flat(c).items() if k not in skip and first.get(k) != v}
            for c in configs]


def main(argv) -> None:
    from experiments.bench.capture_patches import our_patches, patch_scores

    if len(FLAGS.runs) < 2 or not FLAGS.out:
        raise SystemExit("give --runs=<a>,<b>[,...] and --out=<results folder>")
    configs, rows = [], []
    for run in FLAGS.runs:
        with open(os.path.join(run, "config.json")) as f:
            configs.append(json.load(f))
        with open(os.path.join(run, "checkpoints", "elapsed.json")) as f:
            elapsed = json.load(f)
        step = max(int(k) for k in elapsed)
        rows.append({"run": run, "step": step, "train_seconds": float(elapsed[str(step)]),
                     **patch_scores(*our_patches(run))})
        print(rows[-1])
    for row, diff in zip(rows, differences(configs)):
        row["differs"] = diff
    cmd = commands.command("experiments.capture_ab", sys.argv[1:])
    lines = ["# One capture, runs side by side, on the same held-out patches", "",
             "Command:", "", f"    {cmd}", "", f"Machine: {configs[0]['device']}. "
             f"Scene: {configs[0]['scene_summary']}.", "",
             "| run | differs from the first by | steps | training s | PSNR | SSIM | LPIPS "
             "(Alex) |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        diff = ", ".join(f"{k}={v}" for k, v in r["differs"].items()) or "-"
        lines.append(f"| {os.path.basename(r['run'])} | {diff} | {r['step']} | "
                     f"{r['train_seconds']:.0f} | {r['psnr']:.2f} | {r['ssim']:.3f} | "
                     f"{r['lpips_alex']:.3f} |")
    commands.write_result(FLAGS.out, "capture_ab", {"command": cmd, "runs": rows}, lines)


if __name__ == "__main__":
    app.run(main)
