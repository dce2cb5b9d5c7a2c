"""A budget or convergence study's curves so far, from its run root's progress.json, while
it is unfinished (the benchmark writes its report only at the end):

    python -m experiments.bench.interim --run_root=runs/benchmark/<study> --out=<folder>

Writes interim.json (the settings, and each run's step, training seconds, stop and
evaluations), interim.md (the same as tables, with the command that resumes the study
when given as --resume) and curves.png (test PSNR against training seconds), so that a
session that stops before the study ends commits what it has measured. Nothing here is a
final figure: the runs are cut wherever the study stood.
"""

from __future__ import annotations

import json
import os
import sys

from absl import app, flags

from experiments.bench import commands
from experiments.bench.bookkeeping import PROGRESS

flags.DEFINE_string("run_root", "", "The study's run root (holding progress.json).")
flags.DEFINE_string("out", "", "Output folder.")
flags.DEFINE_string("resume", "", "The command that resumes the study (quoted in the report).")
flags.DEFINE_string("note", "", "A line saying where and how the study ran.")
FLAGS = flags.FLAGS


def tables(progress: dict) -> list:
    """Markdown lines: per run, its state and its evaluations."""
    lines = []
    for name, run in progress["runs"].items():
        rate = run["step"] / run["train_seconds"] if run["train_seconds"] else 0.0
        lines += [f"## {name}: step {run['step']}, {run['train_seconds']:.0f} s of training "
                  f"({rate:.2f} steps/s), stop: {run['stop'] or 'not yet'}", "",
                  "| step | training s | PSNR | SSIM | LPIPS (VGG) | MLP points/step |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {c['step']} | {c['seconds']:.0f} | {c['psnr']:.2f} | {c['ssim']:.4f} | "
                  f"{c['lpips_vgg']:.4f} | {c['mlp_points']:.0f} |" for c in run["curve"]]
        lines.append("")
    return lines


def plot(progress: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for name, run in progress["runs"].items():
        curve = run["curve"]
        ax.plot([c["seconds"] for c in curve], [c["psnr"] for c in curve], "o-", label=name)
    ax.set_xscale("log")
    ax.set_xlabel("training seconds")
    ax.set_ylabel("test PSNR (dB)")
    ax.set_title("interim: the study so far")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv) -> None:
    with open(os.path.join(FLAGS.run_root, PROGRESS)) as f:
        progress = json.load(f)
    os.makedirs(FLAGS.out, exist_ok=True)
    cmd = commands.command("experiments.bench.interim", sys.argv[1:])
    commands.write_json(os.path.join(FLAGS.out, "interim.json"),
                        {"command": cmd, "resume": FLAGS.resume, "note": FLAGS.note,
                         **progress})
    plot(progress, os.path.join(FLAGS.out, "curves.png"))
    lines = ["# Interim: an unfinished study's curves so far", "",
             f"Written by `{cmd}`.", ""]
    if FLAGS.note:
        lines += [FLAGS.note, ""]
    if FLAGS.resume:
        lines += ["Resumed (where its run folder survives) by:", "", f"    {FLAGS.resume}", ""]
    lines += ["![test PSNR against training time](curves.png)", "", *tables(progress)]
    with open(os.path.join(FLAGS.out, "interim.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    app.run(main)
